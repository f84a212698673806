"""What the car is asked to do: track and trajectory generation, the reference, the controller's
settings and its vehicle model (shared by controller, monitor and simulator; never the plant's
truth). A simulation scenario is a mission plus a plant (simulator/scenario.py)."""
