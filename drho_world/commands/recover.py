"""`recover` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("recover", help="(not built yet)")
    p.set_defaults(func=lambda args: print("recover: not built yet") or 2)
