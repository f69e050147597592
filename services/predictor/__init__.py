"""Human-pose forecaster (LSTM, Appendix A) and the nominal backend. Built in the predictor issue."""
