"""``python -m dynarend_cli``."""

from dynarend_cli.main import main

raise SystemExit(main())
