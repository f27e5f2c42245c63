<edges>
    <edge id="s0" from="S0a" to="SZ" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="-s0" from="SZ" to="S0a" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="s1" from="SZ" to="SJ" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="-s1" from="SJ" to="SZ" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="s2" from="SJ" to="S1a" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="-s2" from="S1a" to="SJ" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="east" from="S1a" to="N0a" priority="3" numLanes="3" speed="8.3333" shape="195.000,0.000 240.000,0.000 242.615,0.114 245.209,0.456 247.765,1.022 250.261,1.809 252.679,2.811 255.000,4.019 257.207,5.425 259.284,7.019 261.213,8.787 262.981,10.716 264.575,12.793 265.981,15.000 267.189,17.321 268.191,19.739 268.978,22.235 269.544,24.791 269.886,27.385 270.000,30.000 270.000,90.000 269.886,92.615 269.544,95.209 268.978,97.765 268.191,100.261 267.189,102.679 265.981,105.000 264.575,107.207 262.981,109.284 261.213,111.213 259.284,112.981 257.207,114.575 255.000,115.981 252.679,117.189 250.261,118.191 247.765,118.978 245.209,119.544 242.615,119.886 240.000,120.000 195.000,120.000" length="254.301">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2" changeLeft="emergency" changeRight="emergency"/>
        <lane index="2" disallow="pedestrian" width="3.2" changeLeft="emergency" changeRight="emergency"/>
    </edge>
    <edge id="-east" from="N0a" to="S1a" priority="3" numLanes="3" speed="8.3333" shape="195.000,120.000 240.000,120.000 242.615,119.886 245.209,119.544 247.765,118.978 250.261,118.191 252.679,117.189 255.000,115.981 257.207,114.575 259.284,112.981 261.213,111.213 262.981,109.284 264.575,107.207 265.981,105.000 267.189,102.679 268.191,100.261 268.978,97.765 269.544,95.209 269.886,92.615 270.000,90.000 270.000,30.000 269.886,27.385 269.544,24.791 268.978,22.235 268.191,19.739 267.189,17.321 265.981,15.000 264.575,12.793 262.981,10.716 261.213,8.787 259.284,7.019 257.207,5.425 255.000,4.019 252.679,2.811 250.261,1.809 247.765,1.022 245.209,0.456 242.615,0.114 240.000,0.000 195.000,0.000" length="234.195">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2" changeLeft="emergency" changeRight="emergency"/>
        <lane index="2" disallow="pedestrian" width="3.2" changeLeft="emergency" changeRight="emergency"/>
    </edge>
    <edge id="n0" from="N0a" to="NZ" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="-n0" from="NZ" to="N0a" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="n1" from="NZ" to="NJ" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="-n1" from="NJ" to="NZ" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="n2" from="NJ" to="N1a" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="-n2" from="N1a" to="NJ" priority="3" numLanes="3" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="west" from="N1a" to="S0a" priority="3" numLanes="3" speed="8.3333" shape="45.000,120.000 0.000,120.000 -2.615,119.886 -5.209,119.544 -7.765,118.978 -10.261,118.191 -12.679,117.189 -15.000,115.981 -17.207,114.575 -19.284,112.981 -21.213,111.213 -22.981,109.284 -24.575,107.207 -25.981,105.000 -27.189,102.679 -28.191,100.261 -28.978,97.765 -29.544,95.209 -29.886,92.615 -30.000,90.000 -30.000,30.000 -29.886,27.385 -29.544,24.791 -28.978,22.235 -28.191,19.739 -27.189,17.321 -25.981,15.000 -24.575,12.793 -22.981,10.716 -21.213,8.787 -19.284,7.019 -17.207,5.425 -15.000,4.019 -12.679,2.811 -10.261,1.809 -7.765,1.022 -5.209,0.456 -2.615,0.114 -0.000,0.000 45.000,0.000" length="254.301">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2" changeLeft="emergency" changeRight="emergency"/>
        <lane index="2" disallow="pedestrian" width="3.2" changeLeft="emergency" changeRight="emergency"/>
    </edge>
    <edge id="-west" from="S0a" to="N1a" priority="3" numLanes="3" speed="8.3333" shape="45.000,0.000 -0.000,0.000 -2.615,0.114 -5.209,0.456 -7.765,1.022 -10.261,1.809 -12.679,2.811 -15.000,4.019 -17.207,5.425 -19.284,7.019 -21.213,8.787 -22.981,10.716 -24.575,12.793 -25.981,15.000 -27.189,17.321 -28.191,19.739 -28.978,22.235 -29.544,24.791 -29.886,27.385 -30.000,30.000 -30.000,90.000 -29.886,92.615 -29.544,95.209 -28.978,97.765 -28.191,100.261 -27.189,102.679 -25.981,105.000 -24.575,107.207 -22.981,109.284 -21.213,111.213 -19.284,112.981 -17.207,114.575 -15.000,115.981 -12.679,117.189 -10.261,118.191 -7.765,118.978 -5.209,119.544 -2.615,119.886 0.000,120.000 45.000,120.000" length="234.195">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2" changeLeft="emergency" changeRight="emergency"/>
        <lane index="2" disallow="pedestrian" width="3.2" changeLeft="emergency" changeRight="emergency"/>
    </edge>
    <edge id="sd_in" from="SD" to="SJ" priority="1" numLanes="2" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="sd_out" from="SJ" to="SD" priority="1" numLanes="2" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="nd_in" from="ND" to="NJ" priority="1" numLanes="2" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="nd_out" from="NJ" to="ND" priority="1" numLanes="2" speed="8.3333">
        <lane index="0" allow="pedestrian" width="2.5"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
</edges>
