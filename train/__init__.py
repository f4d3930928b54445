"""Command-line programs, imported as ``vapf_env.train``: vapf-train, vapf-eval, vapf-bench. In a
checkout the old name ``train`` is the same package (:mod:`vapf_env._layout`)."""

import sys as _sys

if __name__ == "train":  # a checkout's old top-level name, imported before vapf_env: alias it
    import vapf_env.train as _canonical

    _sys.modules[__name__] = _canonical
