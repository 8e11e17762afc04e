"""check_backends.py is a script run by hand on a GPU host, not a test module."""

collect_ignore = ["check_backends.py"]
