"""The run spec of the recipes: what a config may hold (:mod:`.schema`: each key's type, range and doc,
once), what its ``auto`` values resolve to and the probes its check needs (:mod:`.resolve`), how Hydra
composes it and which keys a command line may set (:mod:`.compose`), and the check a recipe runs
before any work (:mod:`.rules`)."""
