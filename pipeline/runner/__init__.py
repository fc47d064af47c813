"""The runner: stages as declarations (:mod:`.stage`), the resources they are given
(:mod:`.resources`), code versions over import closures (:mod:`.codeversion`), and the run itself
(:mod:`.run`: dependency order, freshness from provenance, windows, progress, atomic appends)."""
