"""``python -m agent``: see agent/process.py."""
from zflock.net.entry import run_role_module

run_role_module("agent")
