"""Commissioning a bench: the excitation sweep and its signals, frequency responses and
their plots, modal identification, and the impulse check of an identified model."""
