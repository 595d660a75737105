"""Safety shields that filter a policy's actions (Gymnasium wrappers)."""

# phi_prime_sup (L, a bound of the barrier) is part of this package's public API
from sttcbf_gym.barrier import phi_prime_sup
from sttcbf_gym.shields.stt_cbf import ShieldDecision, STTCBFShield

__all__ = ["STTCBFShield", "ShieldDecision", "phi_prime_sup"]
