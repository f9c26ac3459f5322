"""`goal` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("goal", help="(not built yet)")
    p.set_defaults(func=lambda args: print("goal: not built yet") or 2)
