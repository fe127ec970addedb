"""The training worker: queue ``training``, one worker process per GPU.

Run it with ``pirqa worker --queues training``; ``pirqa beat`` runs the reconciler beside it.
"""
