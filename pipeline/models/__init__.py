"""The musculoskeletal model and what is built from it: the data locator (:mod:`.data`), the one
place OpenSim models are loaded (:mod:`.model`), the model a recording names or carries
(:mod:`.model_input`), scaling to a patient (:mod:`.scaling`), the strain tables
(:mod:`.strain_tables`, :mod:`.wraps`) and the shoulder's glenohumeral frame (:mod:`.shoulder`)."""
