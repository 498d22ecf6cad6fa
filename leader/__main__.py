"""``python -m leader``: see leader/process.py."""
from zflock.entry import run_role_module

run_role_module("leader")
