"""Tools shared by the test suites and some benchmarks: import them as ``tests.helpers.NAME``.

- :mod:`~tests.helpers.fuzz_kit`: MCAP surgery, byte mutators and hostile inputs.
- :mod:`~tests.helpers.fuzz_campaigns`: the fuzz campaigns (``tests/fuzz``,
  ``benchmarks/bench_fuzz.py``).
- :mod:`~tests.helpers.hub_server`: a small Hugging Face Hub over HTTP on 127.0.0.1.
- :mod:`~tests.helpers.lock_holder`: another process holding a folder's lock.
- :mod:`~tests.helpers.small_disk`: commands run on a small tmpfs, to meet a full disk.
- :mod:`~tests.helpers.fake_checkpoint`: a checkpoint of ``smsp train``'s layout, without torch.

The repository root must be on ``sys.path``: pytest puts it there (``pythonpath`` in
``pyproject.toml``), and so does ``python -m`` run from the root.
"""
