"""Our env and datasets in LeRobot's own tools: ``lerobot-eval --env.type=hmer`` and ``lerobot-train``.

Importing ``hmer_data.lerobot.config`` registers the env type ``hmer`` with LeRobot. LeRobot's
scripts import it through the ``lerobot_env_hmer`` distribution (``plugins/lerobot_env_hmer``), or
with ``--env.discover_packages_path=hmer_data.lerobot`` (which imports every module here). This
package itself imports nothing, so ``import hmer_data`` does not pull in LeRobot.
"""
