"""The benchmarks: scripts run from the repository root (``python benchmarks/NAME.py``). A package so that
the helpers the tests share with them import as ``benchmarks._hostile`` and ``benchmarks._s3server``."""
