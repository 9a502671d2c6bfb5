"""The wire between controller and amplifier: messages, codecs, DBC/C exports and links.

Imports nothing from the rest of piezohil, so amplifier-side tools can use it alone.
"""
