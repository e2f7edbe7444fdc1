"""The time-domain plant of the advancing circuit: a compiled, vectorised simulator."""
