"""Exported policies: ``onnx_export`` writes a checkpoint's network as one ONNX graph with its metadata;
``runtime`` runs one under a ``baku.policy.Policy`` (``--runtime onnx``). The torch-free runner for robot
computers is ``baku_client.runner`` (onnxruntime + numpy only)."""
