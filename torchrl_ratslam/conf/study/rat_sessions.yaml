# Many sessions: the Sargolini rat trajectory's first `seconds`, cut into `sessions` sessions merged in turn
name: rat_sessions
tour: rat
fps: 5.0
seconds: 300.0
sessions: 5
preset: rat_room
