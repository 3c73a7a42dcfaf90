"""bordertwin: the application layer tying twin, agents, recorders and replay together."""

__version__ = "0.1.0"
