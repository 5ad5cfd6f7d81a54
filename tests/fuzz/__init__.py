"""Fuzzing every parser a peer or a file reaches: targets, a seeded mutator, a runner.

* :mod:`fuzz.targets` -- one function per parser (``bytes -> None``) whose only
  allowed exception is :class:`sgi.errors.SGIError`; the seed corpus of each
  lives in ``tests/corpus/<target>/``.
* :mod:`fuzz.mutate` -- a seeded mutation fuzzer (bit flips, truncations,
  splices, length-field edits, msgpack-tree edits), so every input of a run is
  reproducible from ``(seed, index)``.
* :mod:`fuzz.run` -- the runner: ``python tests/fuzz/run.py TARGET --inputs N``
  prints one JSON line (inputs, crashes, hangs, peak RSS); ``--engine atheris``
  runs libFuzzer's coverage-guided search (atheris) with the same targets.
* :mod:`fuzz.make_corpus` -- rebuilds the seed corpus from a real encode of
  Spot and the datagrams of a real stream (the sans-I/O server and client).
"""
