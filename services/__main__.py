"""`python -m services …` is `evfleet …` (what `evfleet up` starts its children with)."""

from services.cli import main

main()
