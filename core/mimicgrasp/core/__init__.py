"""MimicGrasp's simulation core: hand, objects, reference motion, environment, reward,
metrics and the one closed-loop rollout. The trainer and the server both run on it."""
