name: cart_acc
