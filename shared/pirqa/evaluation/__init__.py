"""The paper's evaluation protocol (§4.2): incomplete set, baselines, metrics, tables.

The names and defaults below are what ``pirqa eval --help`` shows; they live here, free of
imports, so that building the CLI parser does not load the harness (and torch).
"""

LEARNED = ("ours", "no_sim", "ssii_patch", "ssii", "uair")
OPENCV = ("telea", "ns")
EXEMPLAR = ("patchmatch", "quilt")  # the exemplar baselines (pypatchmatch; pirqa.quilt)
POINT = ("point",)
METHODS = (*LEARNED, *OPENCV, *EXEMPLAR, *POINT)  # what ``--methods`` may name

PAPER_WINDOWS = 500  # the paper's 500 windows (``--windows 500``)
N_WINDOWS = 20  # default: Inception at 299 x 299 costs ~0.5 s a window per method on a CPU
DEFAULT_STEPS = 30  # per learned method: the CLI default finishes in minutes on a CPU
