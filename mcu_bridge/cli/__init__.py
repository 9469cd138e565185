"""The `mcu-bridge` command: `main` builds the parser and dispatches; each
other module is one subcommand (or a few close ones). Nothing imports `main`
back."""
