"""Pure, vectorised physics of the circuit; each function cites the paper's equation.

- :mod:`~hydrapos.physics.orifice` — orifice law, Eq. (3), and flow coefficients
- :mod:`~hydrapos.physics.series` — series restrictions, Eqs. (11), (14), (24), (26)
- :mod:`~hydrapos.physics.pipes` — pipe friction, Eqs. (19)–(20), local losses, Eq. (21)
- :mod:`~hydrapos.physics.steady` — steady cylinder flow, Eqs. (15)–(18), (27)–(30)
- :mod:`~hydrapos.physics.operating_point` — the implicit steady solution of a whole
  circuit with flow-dependent pipe losses, and each component's drop, Eqs. (5)–(8)
"""
