"""One finger MCU: the paper's IK, control law, estimator, fault detection and the asyncio node."""
