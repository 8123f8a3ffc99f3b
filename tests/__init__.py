"""MOB's test suite: a package, so helpers import as ``tests.factories`` and ``tests.corpus_fixtures``."""
