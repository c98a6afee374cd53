name: egocentric
