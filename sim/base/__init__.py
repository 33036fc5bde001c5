"""What the whole project uses: atomic writes, the CLI error contract, reading a user's text files."""
