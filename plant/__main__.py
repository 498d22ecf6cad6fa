"""``python -m plant``: see plant/process.py."""
from zflock.net.entry import run_role_module

run_role_module("plant")
