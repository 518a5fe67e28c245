"""Tests of the browser viewer (a package, so its conftest does not shadow tests/recon's)."""
