# constant learning rate
