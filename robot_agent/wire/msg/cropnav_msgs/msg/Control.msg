# Take, renew or release control of the agent (srv/control). A take, while
# nobody holds control, is answered with a capability in the reply's data: the
# holder signs every driving message with it (mode, goal, reset, recording,
# release of the e-stop, teleop). Renew and release must be signed too.
# take, renew or release.
string action
# Who takes control (shown to everyone as the status's controller).
string client
