"""The learning core of DRL-DisasterVC(3D) and its baselines: configs, batches, the estimators and
losses of section 4.1, RER, the learner and the acting policy. Pure: no sockets, no processes."""

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.config import ALGO_NAMES, AlgoConfig, make_algo_config
from disastervc.common.algos.learner import Learner, LearnerStats
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.algos.rer import RepetitiveReplay, ReplayStats

__all__ = ["ALGO_NAMES", "ActorPolicy", "AlgoConfig", "Learner", "LearnerStats", "ReplayStats",
           "RepetitiveReplay", "TrajectoryBatch", "make_algo_config"]
