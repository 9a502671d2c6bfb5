"""The MIMSC method: modal gains, time-sharing laws, offline simulation, performance
indices, stability and interval choice, placement, the paper study, and the
runtime design built from a modal model."""
