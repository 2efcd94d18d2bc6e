# Optional git hooks with the same checks as `make lint`, run from the project's .venv (no hook
# repositories to download): `.venv/bin/pip install pre-commit && .venv/bin/pre-commit install`.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (make typecheck)
        entry: make --no-print-directory typecheck
        language: system
        types: [python]
        pass_filenames: false
      - id: import-layers
        name: import layers (make imports)
        entry: make --no-print-directory imports
        language: system
        types: [python]
        pass_filenames: false
