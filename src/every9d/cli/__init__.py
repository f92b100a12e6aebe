"""Command-line interface: `every9d <command> --help`."""
