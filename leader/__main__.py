"""``python -m leader``: see leader/process.py."""
from zflock.net.entry import run_role_module

run_role_module("leader")
