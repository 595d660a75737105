"""Safety shields that filter a policy's actions (Gymnasium wrappers)."""

from sttcbf_gym.shields.stt_cbf import ShieldDecision, STTCBFShield, phi_prime_sup

__all__ = ["STTCBFShield", "ShieldDecision", "phi_prime_sup"]
