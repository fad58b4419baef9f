"""``python -m viik.cli``: the ``viik`` command."""

from viik.cli import main

raise SystemExit(main())
