"""The runtime: the fixed-rate loop, its supervision, the compiled update core, the
design file it reads (numpy only: no FE code) and the rerun logs it writes."""
