"""`bench-perception` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("bench-perception", help="(not built yet)")
    p.set_defaults(func=lambda args: print("bench-perception: not built yet") or 2)
