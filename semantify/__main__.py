from semantify.cli import run

run()
