"""One module per `pac` subcommand: add_arguments(parser) and run(args)."""
