"""MimicGrasp's grasp service: FastAPI over the shared simulation core (no torch)."""
