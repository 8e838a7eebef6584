"""The protocol's names that a command line needs before anything is loaded: the input
topics and the commands (docs/protocol.md). :mod:`mission.protocol` takes them from here."""

INPUT_TOPICS = ("map", "poi", "pose", "rewards")
COMMANDS = ("approve", "reject", "abort", "hold", "land", "return", "replan")
