"""`scenarios` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("scenarios", help="(not built yet)")
    p.set_defaults(func=lambda args: print("scenarios: not built yet") or 2)
