"""DeskInstructionChain-v1 (CALVIN-style chains of instructions): `scene` builds the desk and its
articulated parts, `subtasks` is the subtask library and the chain sampler, `env` the task (rules,
randomisation, success), `oracle` its oracle."""

from tasks.desk_instruction_chain.env import DeskInstructionChainEnv, chain_template  # noqa: F401
