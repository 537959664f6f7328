"""train: fit the IVS CNN ensemble on recorded demonstrations and export it to ONNX.

Reads demos only through ``collect.store.DemoReader``; preprocesses frames with
``deploy.policy.preprocess`` (the one implementation shared with the robot side).
"""
