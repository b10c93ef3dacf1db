from semantify.cli import main

main()
