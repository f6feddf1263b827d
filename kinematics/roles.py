"""The roles of the parameters in an identification (:mod:`kinematics.identifiability`), as plain names: here,
without torch, for the reports that read them from ``identify.csv``."""

BASE, COMBINED, DEPENDENT, UNIDENTIFIABLE = "base", "base (combination)", "combination", "unidentifiable"
ROLES = (BASE, COMBINED, DEPENDENT, UNIDENTIFIABLE)
"""``base``: estimable alone; ``base (combination)``: estimable, but its value stands for a combination
with dependent parameters; ``combination``: enters only through a base parameter's combination;
``unidentifiable``: no effect on the measurements at all."""
