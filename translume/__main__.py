"""``python -m translume``: the ``translume`` command."""

from translume.app.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
