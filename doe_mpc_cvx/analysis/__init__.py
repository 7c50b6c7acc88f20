"""Layer 5, analysis: identification (Monte Carlo), the information ceiling, the offline optimum."""
