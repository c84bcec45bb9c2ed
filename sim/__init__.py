"""Plant and radio stand-in, Gymnasium environment, batched environment, evaluation."""

from gymnasium.envs.registration import register, registry

if "wncs/Codesign-v0" not in registry:
    register(id="wncs/Codesign-v0", entry_point="sim.env:CodesignEnv")
