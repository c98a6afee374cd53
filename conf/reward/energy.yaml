# pay -E_t dt per decision instead of the comfort-speed and urgency terms
energy: true
