"""Subcommand groups of the `didrive` CLI, one module per domain.

Each module defines `register(commands, bench)`, adding its subcommands to the top-level parser
and its benchmarks under `didrive bench`; heavy imports stay inside the command functions so that
`didrive --help` is fast. cli.py lists the modules in COMMAND_MODULES.
"""
