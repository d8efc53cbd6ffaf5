# pre-commit hooks: the same lint and type checks .ci/run runs (bash .ci/setup lint).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
      - id: mypy
        name: mypy (pydantic plugin)
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
