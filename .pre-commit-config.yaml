# pre-commit install   (then every commit runs these on the staged files)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff            # the lint rules of pyproject.toml [tool.ruff.lint]
  - repo: local
    hooks:
      - id: import-linter   # the layer, acyclic and Qt-free contracts of pyproject.toml
        name: import-linter
        entry: lint-imports
        language: system
        pass_filenames: false
        types: [python]
