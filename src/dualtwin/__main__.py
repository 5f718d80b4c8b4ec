"""`python -m dualtwin` runs the CLI."""

from dualtwin.cli import main

main()
