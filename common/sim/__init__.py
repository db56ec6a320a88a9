"""DisasterSim: the 3D disaster-response simulator of the DRL-DisasterVC(3D) paper.

Importing this package registers ``disastervc/DisasterSim-v0`` with Gymnasium::

    import gymnasium, disastervc.common.sim
    env = gymnasium.make("disastervc/DisasterSim-v0", scene="city-earthquake", snr0_db=15.0)
"""

from gymnasium.envs.registration import register, registry

from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.sim.core import EpisodeMetrics, SimCore, SlotResult
from disastervc.common.sim.env import DEFAULT_SCENE, DisasterSimEnv
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.pettingzoo_env import parallel_env
from disastervc.common.sim.scene import Scene, SceneError, bundled_scene_names, load_scene

ENV_ID = "disastervc/DisasterSim-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="disastervc.common.sim.env:DisasterSimEnv")

__all__ = [
    "DEFAULT_SCENE", "ENV_ID", "DisasterSimEnv", "EpisodeMetrics", "Scene", "SceneError", "SimCore", "SimParams",
    "SlotResult", "bundled_scene_names", "load_scene",
]
__all__ += ["BatchedDisasterSim", "parallel_env"]
