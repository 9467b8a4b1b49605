"""``python -m pipelines``: the end-to-end jobs."""

from pipelines.cli import main

main()
