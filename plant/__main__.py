"""``python -m plant``: see plant/process.py."""
from zflock.entry import run_role_module

run_role_module("plant")
