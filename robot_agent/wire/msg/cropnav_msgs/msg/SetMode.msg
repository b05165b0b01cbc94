# Ask for a mode: idle, teleop, collect or navigate (e-stop has its own request).
string mode
# For teleop: the client that asks for control.
string client
