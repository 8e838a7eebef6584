# `pre-commit install` once; the hook runs the linter that .ci/run runs (no download: it
# uses the ruff installed by `pip install -e '.[test]'`).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
