"""The campaign (the paper's experiments): a package; :mod:`.config` holds it while it is split by job."""

from sim_bridge.experiments.campaign.config import *  # noqa: F401,F403
