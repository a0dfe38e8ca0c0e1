"""immhil: fieldbus HIL gateway and MPC for servo-pump driven injection molding machines.

The control concept is that of Froehlich, Kemmetmueller, Kugi, "Model-predictive control of
servo-pump driven injection molding machines" (IEEE TCST, 2020), called "the paper" in the
docstrings; equation numbers refer to it.
"""

__version__ = "0.1.0"
