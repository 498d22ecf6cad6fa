"""The network shell: everything that touches Zenoh or the bytes on the wire.

    wire        the message schema (versioned msgpack, validated on decode)
    keys        every key expression of a run, under zflock/<run id>/
    transport   Zenoh session configuration, readiness, wake-ups
    roleproc    the role process loop (flags, stop signals, the answer-the-plant loop, logging)
    cliargs     the role processes' command-line flags
    entry       ``python -m agent|plant|leader``

The math (zflock.core and the role step functions) imports none of this.
"""
