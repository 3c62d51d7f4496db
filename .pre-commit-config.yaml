# pre-commit install   (then every commit runs ruff's lint and format on the files it touches)
# The rev is the ruff of the lint extra in pyproject.toml; tests/test_house_rules.py keeps them equal.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
