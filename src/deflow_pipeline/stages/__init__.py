"""Pipeline stages: one public function each, callable from Python; the CLI and Makefile only call them."""
