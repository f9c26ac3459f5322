"""`inspect` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("inspect", help="(not built yet)")
    p.set_defaults(func=lambda args: print("inspect: not built yet") or 2)
