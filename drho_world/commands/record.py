"""`record` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("record", help="(not built yet)")
    p.set_defaults(func=lambda args: print("record: not built yet") or 2)
