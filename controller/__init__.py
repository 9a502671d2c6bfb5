"""The controller: the MIMSC method (``controller.method``), the fixed-rate runtime
(``controller.runtime``), commissioning a bench (``controller.commission``) and the
``piezohil`` command line."""
