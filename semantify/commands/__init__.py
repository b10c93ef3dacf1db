"""CLI commands, one module per concern; each defines ``register(app)``.

Keep module-level imports light (typer, the standard library): heavy libraries load inside
the command functions, so ``semantify --help`` stays fast.
"""
