"""What decides the motion: preprocessing, the ONNX ensemble, the servo, the coarse planner, CAL.

- ``preprocess``: the crop and colour crop, the one implementation ``train`` uses too;
- ``onnx_policy``: ``OnnxEnsemble``, the exported ensemble in onnxruntime (no torch), its vote;
- ``uncertainty``: the ensemble's safety signal (disagreement, out-of-distribution features);
- ``servo``: ``VisualServo``, the 10 Hz correction loop between approach and completion;
- ``coarse``: the open-loop planner (approach and completion of picks and places);
- ``cal``: the calibrated baseline's compensator (an ONNX tip model inverted iteratively).

Everything here takes a ``Robot`` and a ``Camera`` by protocol; nothing builds hardware.

May import: core, vision.
"""
