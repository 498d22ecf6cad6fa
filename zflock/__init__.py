"""zflock: distributed adaptive flocking of Lagrange networks over Zenoh.

    zflock.core   the pure core (models, potentials, graph, scenario, log record)
    zflock.net    the network shell (wire schema, key expressions, transport, role loop)
"""
__version__ = "0.1.0"
