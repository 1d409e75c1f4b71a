from gstlo_cli.cli.app import main

main()
