"""The protocol's names that a command line needs before anything is loaded: the input
topics, the commands and their keys (docs/protocol.md). :mod:`mission.protocol` takes them
from here."""

INPUT_TOPICS = ("map", "poi", "pose", "rewards")
COMMANDS = ("approve", "reject", "abort", "hold", "land", "return", "replan")


def command_key(prefix: str, name: str, identity: str | None = None) -> str:
    """The key of command ``name``: ``<p>cmd/<name>``, or under an identity
    ``<p>cmd/<name>/<identity>`` (``*`` for a key expression over names or identities;
    docs/security.md)."""
    return f"{prefix}cmd/{name}" + (f"/{identity}" if identity is not None else "")
