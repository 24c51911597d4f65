"""`python -m services …` is `evfleet …` (what `evfleet up` starts its children with)."""

from services.stopping import die_with_parent

die_with_parent()  # a child of `up`: stopped by the kernel if `up` is killed outright (before the imports)

from services.cli import main  # noqa: E402

main()
