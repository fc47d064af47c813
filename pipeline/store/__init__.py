"""The store's parts below the recording API (:mod:`pipeline.recording`): the typed channel
(:mod:`.channel`), its protobuf frames (:mod:`.encoding`), MCAP reading and writing
(:mod:`.mcap_io`, :mod:`.mcap_scan`), provenance records (:mod:`.provenance`) and atomic file
replacement (:mod:`.atomic`).

This ``__init__`` imports nothing, so a kernel that takes a :class:`~.channel.Channel` does not
bring the recording API into its code version (:mod:`pipeline.runner.codeversion`)."""
