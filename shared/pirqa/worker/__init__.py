"""What the workers of several services share: their inputs and their device.

- :mod:`pirqa.worker.inputs`: the upload and structure of a job read from the database, and
  the committed cloud fetched from the object store and read (stages ``download`` and ``read``);
- :mod:`pirqa.worker.results`: what a job records in its ``result`` (the model it used, the
  bytes it read);
- :mod:`pirqa.worker.preview`: the top-down preview of a committed upload (the projector
  renders it at commit);
- :mod:`pirqa.worker.runtime`: the torch device of a pool process and the models it keeps,
  made lazily after Celery has forked (no torch import at module level).
"""
