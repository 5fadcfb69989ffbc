"""MimicGrasp's offline PPO trainer: batched environments over ``mimicgrasp.core``, the
paper's four reward settings as presets, ONNX export and evaluation."""
