from genls_cli.app import main

main()
