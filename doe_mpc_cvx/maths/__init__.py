"""Layer 2, the maths: sensitivities and the Fisher information, impulse responses, signals, excitation."""
