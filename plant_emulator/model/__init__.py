"""The plant model: materials, the piezo-beam finite elements, modal analysis, exact
discretisation, sensors, the rig file and its schema, the truth model, and the modal
model type that both the FE model and identification produce."""
