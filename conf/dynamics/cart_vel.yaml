name: cart_vel
