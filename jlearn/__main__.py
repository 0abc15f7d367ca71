"""`python -m jlearn`: the Hydra application (see jlearn.app)."""

from jlearn.app import main

if __name__ == "__main__":
    main()
