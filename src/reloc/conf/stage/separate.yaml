# Stage one: colour and depth streams trained at once, each with its own pose output and loss
name: separate
