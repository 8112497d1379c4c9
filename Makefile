# The two commands of README.md. Both bootstrap the environment first.
.PHONY: demo test lint bootstrap

bootstrap:
	@tools/bootstrap.sh

demo: bootstrap
	.venv/bin/layup demo --out out/demo

test: bootstrap
	.venv/bin/python -m pytest -n 2 -q

lint: bootstrap
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
