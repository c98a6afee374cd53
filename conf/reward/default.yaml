# SPEC section 6 defaults (every coefficient is an override: reward.c_e=2)
c_g: 10.0
c_p: 1.0
c_v: 0.75
c_e: 1.0
c_c: 0.05
c_t: 0.005
v_0: 1.33
energy: false
