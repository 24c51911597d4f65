"""`python -m services …` is `evfleet …` (what `evfleet up` starts its children with).

Not `python -m common.cli`: that would load common.cli twice (as __main__ and as common.cli), and
the exceptions raised by one copy would not be caught by the other.
"""

from common.cli import main

main()
