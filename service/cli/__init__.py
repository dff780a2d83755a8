"""The `egomono4d` command line (console script `egomono4d = service.cli.main:main`)."""
