# Shortcuts for developers; the scripts need only bash (no make on a fresh Debian).
.PHONY: venv demo test bench clean

venv:
	scripts/venv.sh

demo:
	scripts/demo.sh

test:
	scripts/test.sh

bench: venv
	.venv/bin/grass-sim bench

clean:
	rm -rf .venv build out *.egg-info
