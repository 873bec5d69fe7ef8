"""Episodes and where they live: the episode record, the declared observation schema (:mod:`.schema`), the
append-only store, the window protocol, the observation sets, collection from MetaWorld, and import/export
(:mod:`evta.data.io`)."""
