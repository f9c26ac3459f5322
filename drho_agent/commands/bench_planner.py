"""`bench-planner` (placeholder until its module lands)."""


def register(sub) -> None:
    p = sub.add_parser("bench-planner", help="(not built yet)")
    p.set_defaults(func=lambda args: print("bench-planner: not built yet") or 2)
