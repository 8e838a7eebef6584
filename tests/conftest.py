"""Our own tests use the fixtures we publish for users' scripted tests (docs/mission.md)."""

pytest_plugins = ["mission.pytest_plugin"]
