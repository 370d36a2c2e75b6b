"""jointsim: simulate an electric-motor joint simulator (a servo motor behind a torsion spring
that makes a tightening tool feel a screw joint)."""

__version__ = "0.1.0"
