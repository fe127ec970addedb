"""``pirqa warmup``: compile the Numba kernels into the cache, so no job pays for it."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("warmup", help="compile the Numba kernels into the on-disk cache",
                       description="Run the worker's commands on small structures so that every "
                                   "Numba kernel is compiled and cached (NUMBA_CACHE_DIR, or "
                                   "beside the modules): a fresh worker's first job then loads "
                                   "machine code instead of compiling it. Images run this while "
                                   "building; run it after installing on a bare machine.")
    p.set_defaults(func=run)


def run(args) -> int:
    from pirqa.warmup import compile_kernels, main_report

    print(main_report(compile_kernels(args.run_command)))
    return 0
