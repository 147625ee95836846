"""The CLI's subcommands with a module of their own (the top layer, with nsbc_rt.cli)."""
