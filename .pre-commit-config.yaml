# optional: `pip install pre-commit && pre-commit install` runs what .ci/run checks before each commit
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
