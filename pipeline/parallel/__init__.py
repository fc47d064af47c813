"""Helper processes: how they are started (:mod:`.processes`) and the one request/reply protocol
they speak (:mod:`.workers`). Below everything that builds models or solves frames in helpers."""
