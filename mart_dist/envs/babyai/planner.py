"""Expert trajectories on the ``babyai`` backend from minigrid's ``BabyAIBot`` planner.

The bot plans one sub-task at a time (BabyAI's grammar nests at most two clauses); its
primitive actions are recorded as the text actions the agent would have to say.
"""

from __future__ import annotations

from minigrid.utils.baby_ai_bot import BabyAIBot

from ...errors import PlannerGaveUp
from ...records import Task
from ..base import Observation
from .env import BabyAIEnv

SOURCE = "babyai_bot"


def run_bot(env: BabyAIEnv, task: Task, seed: int, max_steps: int) -> tuple[list[Observation], list[str], bool]:
    """Roll the planner out; returns observations (one more than actions), actions, success."""
    obs = env.reset(task, seed)
    subs = task.spec_dict["subtasks"]
    observations, actions = [obs], []
    bot, bot_for = None, -1
    success = False
    while len(actions) < max_steps:
        k = env.current_subtask
        if k != bot_for:  # the level's mission is the current sub-task (BabyAIEnv keeps it so)
            bot, bot_for = BabyAIBot(env.level), k
        primitive = bot.replan()
        if primitive == env.level.actions.done:
            break  # the bot believes it is done but the verifier disagrees
        fixed = subs[k].get("fixed")
        text = env.action_text(primitive, prefer_next_to=f"{fixed[1]} {fixed[0]}" if fixed else None)
        if text is None:  # seen once in 8,000 generated tasks: a trajectory the agent could not say
            raise PlannerGaveUp(f"{task.task_id}: the planner chose {primitive.name!r}, which no text action says here")
        obs, info = env.step(text)
        observations.append(obs)
        actions.append(text)
        if not info.valid:
            raise PlannerGaveUp(f"{task.task_id}: planner action {text!r} rejected: {info.error}")
        if info.success:
            success = True
            break
    return observations, actions, success
