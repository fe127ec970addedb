"""The inference worker: queue ``inference``, one worker process per GPU.

Run it with ``CUDA_VISIBLE_DEVICES=<n> pirqa worker --queues inference`` (concurrency 1).
"""
