"""``python -m rbencore_nav``: the ``rbencore-nav`` command line."""

from rbencore_nav.cli.main import entrypoint

if __name__ == "__main__":
    entrypoint()
