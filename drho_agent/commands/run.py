"""`run` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("run", help="(not built yet)")
    p.set_defaults(func=lambda args: print("run: not built yet") or 2)
