"""`launch` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("launch", help="(not built yet)")
    p.set_defaults(func=lambda args: print("launch: not built yet") or 2)
