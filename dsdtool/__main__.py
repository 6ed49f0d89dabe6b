"""``python -m dsdtool``: the same CLI as the ``dsdtool`` console script."""

from dsdtool.cli import main

if __name__ == "__main__":
    main()
