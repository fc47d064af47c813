"""What is measured about the pipeline rather than about a patient: validation against the
published solver and EMG (:mod:`.validate`), benchmarks (:mod:`.bench`) and the model-uncertainty
study (:mod:`.study`)."""
