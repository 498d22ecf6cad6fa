"""zflock: the pure core shared by every role (models, potentials, graph, scenario, log
record) and the protocol (wire schema, key expressions, Zenoh transport config)."""
__version__ = "0.1.0"
