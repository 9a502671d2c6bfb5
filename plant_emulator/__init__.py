"""The plant: its model (``plant_emulator.model``: materials, the piezo-beam finite elements,
modal analysis, discretisation, sensors, rig files), and the emulator process that runs it on
the far side of a link (amplifier, safety, excitation, the loop kernel both processes share)."""
