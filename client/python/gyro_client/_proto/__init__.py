"""Generated gRPC stubs of gyro.sim.v1 and gyro.learner.v1 (client/python/generate_stubs.sh).

Do not edit: regenerate with `client/python/generate_stubs.sh`; CI checks they are current.
"""
