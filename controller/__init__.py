"""The controller: MIMSC design, modal observer, offline simulation, placement, the
fixed-rate runtime loop, rerun logging and the ``piezohil`` command line."""
