"""The test suite: the project's tests, and in :mod:`tests.helpers` the tools they share."""
