"""Built-in plugins: each module here is registered under its module name, so it can be blocked."""
