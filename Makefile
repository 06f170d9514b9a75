# The two commands of the README. Both install what is missing first.
.PHONY: demo test setup lint openapi clean

demo:            ## map a synthetic sequence end-to-end through the HTTP API (embedded mode)
	scripts/demo $(ARGS)

test:            ## install, start Redis when none answers, run the whole test suite
	scripts/test $(ARGS)

setup:
	scripts/setup --dev

lint:
	.venv/bin/ruff check scarf_service tests
	.venv/bin/mypy

openapi:         ## regenerate api/openapi.json from the app
	.venv/bin/scarf openapi --out api/openapi.json

clean:
	rm -rf out .pytest_cache .ruff_cache
