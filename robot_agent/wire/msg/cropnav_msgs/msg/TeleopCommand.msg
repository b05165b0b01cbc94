# An operator's drive command. The agent applies it only while it holds
# control and keeps arriving: a gap longer than the deadman timeout stops the car.
std_msgs/Header header
# Increases by one per command from a client; a repeated or older one is dropped.
uint32 seq
# Which browser or tool sent it (only the holder of control is obeyed).
string client
ackermann_msgs/AckermannDrive drive
