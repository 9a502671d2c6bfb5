"""The plant: materials, the piezo-beam finite-element model, modal analysis, rig files,
exact discretisation and the emulator process that serves a link."""
