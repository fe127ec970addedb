"""The projection worker: queue ``projection``; a cloud and a footprint in, an MCOP file out.

Run it with ``pirqa worker --queues projection``.
"""
