"""``python -m slicecli``: the command line (so ``torchrun -m slicecli train ...`` can start it)."""

from slicecli.cli import main

if __name__ == "__main__":
    main()
