"""A learned approximate GEM-SMPC policy (`docs/policy.md`): the policy file and its numpy
reference (`gemsmpc.policy.file`). The DAgger training job that makes it runs closed loops,
so it lives with the experiments (`gemsmpc.experiments.dagger`); the study controller is
`gemsmpc.controllers.policy` (`gem-policy`)."""

from gemsmpc.policy.file import (
    PolicyFile,
    load_policy,
    policy_sha256,
    reference_decide,
    save_policy,
)

__all__ = ["PolicyFile", "load_policy", "policy_sha256", "reference_decide", "save_policy"]
