"""DisasterVC: DRL-DisasterVC(3D) and the DisasterSim simulator.

`disastervc.common` is the shared library (simulator, models, algorithms, wire protocol, metrics,
config); `disastervc.services` holds one package per process a person can start.
"""

__version__ = "0.1.0"
