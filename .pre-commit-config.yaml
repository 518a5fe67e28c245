# pre-commit install: before each commit, the checks of `make lint` on the staged Python files
# of src/, tests/ and experiments/. Local hooks run the ruff that the dev extra installs, so
# nothing is downloaded (it works offline) and its version is the one `make lint` uses.
repos:
  - repo: local
    hooks:
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types: [python]
        files: ^(src|tests|experiments)/
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
        files: ^(src|tests|experiments)/
