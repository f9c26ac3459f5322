"""`bench-world` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("bench-world", help="(not built yet)")
    p.set_defaults(func=lambda args: print("bench-world: not built yet") or 2)
