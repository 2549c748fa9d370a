"""Helpers the tests share: import them as ``from tests.helpers.<module> import ...``."""
