"""Fuzz the config loaders: random TOML documents of the real sections and keys, mutated bytes.

    python benchmarks/fuzz_config.py [--n 100000]

``load_agent_config`` and ``load_sim_config`` must end in a ConfigError of one line naming the
file, or a valid config; never a traceback.
"""

from __future__ import annotations

import sys

from fuzz_run import run
from fuzz_targets import ConfigHarness, config_documents

if __name__ == "__main__":
    sys.exit(run(__doc__, {"config": (config_documents(), ConfigHarness, lambda h, d: h.feed(d))}))
