"""Run recorder (MCAP), offline analysis, analytic sweeps, coronagraph and dark-hole contrast."""
