"""Real-time controller: modal reconstruction, integrator and predictive controllers, analytic loop model, RTC node."""
