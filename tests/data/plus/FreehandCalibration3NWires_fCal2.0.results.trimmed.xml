<!-- PLUS fCal's FreehandCalibration3NWires_fCal2.0.results.xml (PlusLibData, BSD-3-Clause, LICENSE here), trimmed by usvs: the result, the error statistics and the segmented points of calibration frames 0-11 -->
<ProbeCalibrationResult version="2.0">
  <CalibrationResults>
    <Transform From="Image" To="Probe" Matrix="         -0.000519165 0.0744587 0.000837223 11.2137         -0.0803067 -6.68987e-005 0.00174527 48.4162         0.00181709 -0.000804192 0.0773718 -0.398993         0 0 0 1" />
  </CalibrationResults>
  <ErrorReport>
    <ReprojectionError3DStatistics ValidationMeanMm="0.539932" ValidationStdDevMm="0.223536" CalibrationMeanMm="0.479116" CalibrationStdDevMm="0.22656" />
    <ReprojectionError2DStatistics>
      <Wire Name="7:G1_g1" ValidationMeanPx="3.76608 0.507533" ValidationStdDevPx="4.60637 1.94084" CalibrationMeanPx="4.06465 0.914865" CalibrationStdDevPx="4.15228 2.37901" />
      <Wire Name="8:L1_h1" ValidationMeanPx="-2.24858 -0.483574" ValidationStdDevPx="4.35077 1.80755" CalibrationMeanPx="-0.766792 -0.102771" CalibrationStdDevPx="4.38337 1.97441" />
      <Wire Name="9:M1_m1" ValidationMeanPx="-3.8441 2.31486" ValidationStdDevPx="4.22766 2.46426" CalibrationMeanPx="-4.99292 2.61808" CalibrationStdDevPx="4.31832 2.18796" />
      <Wire Name="4:G3_g3" ValidationMeanPx="5.61379 -4.50138" ValidationStdDevPx="4.62272 1.62898" CalibrationMeanPx="5.66644 -4.04393" CalibrationStdDevPx="4.4239 2.07239" />
      <Wire Name="5:H3_l3" ValidationMeanPx="1.39303 0.350067" ValidationStdDevPx="3.74148 1.798" CalibrationMeanPx="1.08878 -0.214254" CalibrationStdDevPx="3.27812 2.19571" />
      <Wire Name="6:M3_m3" ValidationMeanPx="-1.42348 4.19575" ValidationStdDevPx="4.96621 2.01555" CalibrationMeanPx="-3.31016 3.89845" CalibrationStdDevPx="4.02166 2.12192" />
      <Wire Name="1:H5_h5" ValidationMeanPx="1.05653 -0.302302" ValidationStdDevPx="4.0291 1.83943" CalibrationMeanPx="2.22232 0.141502" CalibrationStdDevPx="4.53145 2.12241" />
      <Wire Name="2:L5_i5" ValidationMeanPx="-2.48513 -0.65625" ValidationStdDevPx="4.22578 1.88789" CalibrationMeanPx="-0.922811 -0.188804" CalibrationStdDevPx="5.15121 2.02239" />
      <Wire Name="3:M5_m5" ValidationMeanPx="-2.28536 -1.34263" ValidationStdDevPx="5.02972 2.00435" CalibrationMeanPx="-3.45283 -1.03977" CalibrationStdDevPx="4.90565 2.45244" />
    </ReprojectionError2DStatistics>
    <CalibrationData>
      <Frame Index="0" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="592.1 195.808 0" />
          <Point WireName="8:L1_h1" Position="498.569 187.81 0" />
          <Point WireName="9:M1_m1" Position="208.028 175.915 0" />
          <Point WireName="4:G3_g3" Position="584.254 324.58 0" />
          <Point WireName="5:H3_l3" Position="288.568 312.016 0" />
          <Point WireName="6:M3_m3" Position="203.753 308.829 0" />
          <Point WireName="1:H5_h5" Position="514.388 461.689 0" />
          <Point WireName="2:L5_i5" Position="438.79 456.423 0" />
          <Point WireName="3:M5_m5" Position="194.347 441.71 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="498.569 187.81 0 1" PositionInProbeFrame="24.8858 7.84206 0.7266 1" />
          <MiddleWire PositionInImageFrame="288.568 312.016 0 1" PositionInProbeFrame="34.0736 24.3626 0.793687 1" />
          <MiddleWire PositionInImageFrame="438.79 456.423 0 1" PositionInProbeFrame="44.7682 12.5356 0.0463263 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.643378" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.27758" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.6451" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="1" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="590.81 196.953 0" />
          <Point WireName="8:L1_h1" Position="497.185 188.564 0" />
          <Point WireName="9:M1_m1" Position="206.594 174.468 0" />
          <Point WireName="4:G3_g3" Position="583.274 325.611 0" />
          <Point WireName="5:H3_l3" Position="288.046 311.735 0" />
          <Point WireName="6:M3_m3" Position="201.995 308.503 0" />
          <Point WireName="1:H5_h5" Position="513.334 462.281 0" />
          <Point WireName="2:L5_i5" Position="437.306 456.919 0" />
          <Point WireName="3:M5_m5" Position="192.844 441.112 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="497.185 188.564 0 1" PositionInProbeFrame="24.9725 8.09113 0.711149 1" />
          <MiddleWire PositionInImageFrame="288.046 311.735 0 1" PositionInProbeFrame="34.1553 24.5173 0.950627 1" />
          <MiddleWire PositionInImageFrame="437.306 456.919 0 1" PositionInProbeFrame="44.8505 12.8015 0.0986835 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.526621" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.31561" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.496612" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="2" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="589.619 194.816 0" />
          <Point WireName="8:L1_h1" Position="494.818 186.527 0" />
          <Point WireName="9:M1_m1" Position="206.625 174.364 0" />
          <Point WireName="4:G3_g3" Position="584.348 322.843 0" />
          <Point WireName="5:H3_l3" Position="288.226 310.517 0" />
          <Point WireName="6:M3_m3" Position="202.084 307.548 0" />
          <Point WireName="1:H5_h5" Position="511.751 458.698 0" />
          <Point WireName="2:L5_i5" Position="434.243 455 0" />
          <Point WireName="3:M5_m5" Position="193.748 440.267 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="494.818 186.527 0 1" PositionInProbeFrame="24.9439 8.02043 0.730987 1" />
          <MiddleWire PositionInImageFrame="288.226 310.517 0 1" PositionInProbeFrame="34.1639 24.3431 0.759159 1" />
          <MiddleWire PositionInImageFrame="434.243 455 0 1" PositionInProbeFrame="44.8098 12.748 0.267961 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.756504" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.26601" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.805104" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="3" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="590.177 195.311 0" />
          <Point WireName="8:L1_h1" Position="494.807 187.95 0" />
          <Point WireName="9:M1_m1" Position="205.254 175.713 0" />
          <Point WireName="4:G3_g3" Position="583.093 324.01 0" />
          <Point WireName="5:H3_l3" Position="285.738 311.881 0" />
          <Point WireName="6:M3_m3" Position="200.871 307.933 0" />
          <Point WireName="1:H5_h5" Position="511.569 461.664 0" />
          <Point WireName="2:L5_i5" Position="434.08 456.835 0" />
          <Point WireName="3:M5_m5" Position="190.152 441.064 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="494.807 187.95 0 1" PositionInProbeFrame="24.7894 8.20563 0.804058 1" />
          <MiddleWire PositionInImageFrame="285.738 311.881 0 1" PositionInProbeFrame="34.0175 24.6323 0.638329 1" />
          <MiddleWire PositionInImageFrame="434.08 456.835 0 1" PositionInProbeFrame="44.6701 12.876 0.164695 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.668207" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.1536" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.744448" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="4" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="590.093 195.715 0" />
          <Point WireName="8:L1_h1" Position="495.324 187.959 0" />
          <Point WireName="9:M1_m1" Position="207.326 174.606 0" />
          <Point WireName="4:G3_g3" Position="582.608 324.659 0" />
          <Point WireName="5:H3_l3" Position="289.159 311.346 0" />
          <Point WireName="6:M3_m3" Position="201.97 309.252 0" />
          <Point WireName="1:H5_h5" Position="511.194 461.297 0" />
          <Point WireName="2:L5_i5" Position="433.703 456.383 0" />
          <Point WireName="3:M5_m5" Position="194.943 441.169 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="495.324 187.959 0 1" PositionInProbeFrame="24.8833 8.15585 0.998313 1" />
          <MiddleWire PositionInImageFrame="289.159 311.346 0 1" PositionInProbeFrame="34.0772 24.3725 1.2178 1" />
          <MiddleWire PositionInImageFrame="433.703 456.383 0 1" PositionInProbeFrame="44.7367 12.936 0.677132 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.803734" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.57202" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.931986" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="5" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="591.741 195.822 0" />
          <Point WireName="8:L1_h1" Position="496.838 188.412 0" />
          <Point WireName="9:M1_m1" Position="207.243 176.586 0" />
          <Point WireName="4:G3_g3" Position="584.459 324.773 0" />
          <Point WireName="5:H3_l3" Position="288.781 313.43 0" />
          <Point WireName="6:M3_m3" Position="201.941 311.063 0" />
          <Point WireName="1:H5_h5" Position="512.991 462.053 0" />
          <Point WireName="2:L5_i5" Position="435.982 457.43 0" />
          <Point WireName="3:M5_m5" Position="194.478 442.993 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="496.838 188.412 0 1" PositionInProbeFrame="24.8666 8.13557 0.550385 1" />
          <MiddleWire PositionInImageFrame="288.781 313.43 0 1" PositionInProbeFrame="34.0429 24.4473 0.66995 1" />
          <MiddleWire PositionInImageFrame="435.982 457.43 0 1" PositionInProbeFrame="44.7296 12.8864 0.0518004 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.434831" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.15557" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.581815" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="6" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="591.709 198.807 0" />
          <Point WireName="8:L1_h1" Position="496.529 190.62 0" />
          <Point WireName="9:M1_m1" Position="210.983 179.267 0" />
          <Point WireName="4:G3_g3" Position="584.99 327.294 0" />
          <Point WireName="5:H3_l3" Position="292.106 315.468 0" />
          <Point WireName="6:M3_m3" Position="205.848 313.864 0" />
          <Point WireName="1:H5_h5" Position="513.036 463.543 0" />
          <Point WireName="2:L5_i5" Position="436.294 459.269 0" />
          <Point WireName="3:M5_m5" Position="199.379 445.905 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="496.529 190.62 0 1" PositionInProbeFrame="24.9228 8.02288 0.962438 1" />
          <MiddleWire PositionInImageFrame="292.106 315.468 0 1" PositionInProbeFrame="34.1081 24.2355 0.914192 1" />
          <MiddleWire PositionInImageFrame="436.294 459.269 0 1" PositionInProbeFrame="44.7853 12.7578 0.462686 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.82609" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.32745" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.836324" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="7" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="594.732 200.994 0" />
          <Point WireName="8:L1_h1" Position="496.385 192.682 0" />
          <Point WireName="9:M1_m1" Position="212.335 180.156 0" />
          <Point WireName="4:G3_g3" Position="588.657 328.989 0" />
          <Point WireName="5:H3_l3" Position="297.992 316.851 0" />
          <Point WireName="6:M3_m3" Position="207.18 314.308 0" />
          <Point WireName="1:H5_h5" Position="516.402 465.079 0" />
          <Point WireName="2:L5_i5" Position="435.41 460.369 0" />
          <Point WireName="3:M5_m5" Position="197.736 447.85 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="496.385 192.682 0 1" PositionInProbeFrame="25.227 8.11614 1.07776 1" />
          <MiddleWire PositionInImageFrame="297.992 316.851 0 1" PositionInProbeFrame="34.4626 23.7682 1.26043 1" />
          <MiddleWire PositionInImageFrame="435.41 460.369 0 1" PositionInProbeFrame="45.0839 12.8239 0.775129 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.84746" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.55067" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.977123" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="8" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="596.045 201.624 0" />
          <Point WireName="8:L1_h1" Position="493.978 192.774 0" />
          <Point WireName="9:M1_m1" Position="212.461 177.74 0" />
          <Point WireName="4:G3_g3" Position="588.805 329.311 0" />
          <Point WireName="5:H3_l3" Position="303.558 315.95 0" />
          <Point WireName="6:M3_m3" Position="207.449 313.263 0" />
          <Point WireName="1:H5_h5" Position="516.658 465.951 0" />
          <Point WireName="2:L5_i5" Position="433.501 460.48 0" />
          <Point WireName="3:M5_m5" Position="197.651 446.991 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="493.978 192.774 0 1" PositionInProbeFrame="25.2691 8.42178 1.01482 1" />
          <MiddleWire PositionInImageFrame="303.558 315.95 0 1" PositionInProbeFrame="34.5086 23.3874 1.41353 1" />
          <MiddleWire PositionInImageFrame="433.501 460.48 0 1" PositionInProbeFrame="45.1328 13.0491 0.564255 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.741316" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.64239" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.769475" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="9" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="594.044 200.549 0" />
          <Point WireName="8:L1_h1" Position="489.268 192.91 0" />
          <Point WireName="9:M1_m1" Position="212.78 179.638 0" />
          <Point WireName="4:G3_g3" Position="588.685 329.037 0" />
          <Point WireName="5:H3_l3" Position="307.311 317.132 0" />
          <Point WireName="6:M3_m3" Position="208.02 315.028 0" />
          <Point WireName="1:H5_h5" Position="516.156 465.698 0" />
          <Point WireName="2:L5_i5" Position="428.367 460.323 0" />
          <Point WireName="3:M5_m5" Position="200.361 447.445 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="489.268 192.91 0 1" PositionInProbeFrame="25.2336 8.52329 0.958248 1" />
          <MiddleWire PositionInImageFrame="307.311 317.132 0 1" PositionInProbeFrame="34.4911 22.9752 1.31035 1" />
          <MiddleWire PositionInImageFrame="428.367 460.323 0 1" PositionInProbeFrame="45.0436 13.3097 1.11677 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.861997" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.59891" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="1.31604" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="10" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="595.995 202.575 0" />
          <Point WireName="8:L1_h1" Position="489.01 195.192 0" />
          <Point WireName="9:M1_m1" Position="213.381 182.247 0" />
          <Point WireName="4:G3_g3" Position="590.987 331.049 0" />
          <Point WireName="5:H3_l3" Position="309.252 319.944 0" />
          <Point WireName="6:M3_m3" Position="208.471 317.761 0" />
          <Point WireName="1:H5_h5" Position="517.612 466.343 0" />
          <Point WireName="2:L5_i5" Position="428.735 462.571 0" />
          <Point WireName="3:M5_m5" Position="201.791 449.536 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="489.01 195.192 0 1" PositionInProbeFrame="25.3456 8.62614 0.688142 1" />
          <MiddleWire PositionInImageFrame="309.252 319.944 0 1" PositionInProbeFrame="34.6335 22.8552 0.866589 1" />
          <MiddleWire PositionInImageFrame="428.735 462.571 0 1" PositionInProbeFrame="45.1669 13.3398 0.743943 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.63605" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.21595" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.995514" />
        </ReprojectionError3DList>
      </Frame>
      <Frame Index="11" SegmentationStatus="OK">
        <SegmentedPoints>
          <Point WireName="7:G1_g1" Position="596.468 206.11 0" />
          <Point WireName="8:L1_h1" Position="487.718 197.709 0" />
          <Point WireName="9:M1_m1" Position="212.077 183.667 0" />
          <Point WireName="4:G3_g3" Position="590.942 333.782 0" />
          <Point WireName="5:H3_l3" Position="309.881 322.189 0" />
          <Point WireName="6:M3_m3" Position="206.992 319.821 0" />
          <Point WireName="1:H5_h5" Position="517.803 469.334 0" />
          <Point WireName="2:L5_i5" Position="427.871 464.893 0" />
          <Point WireName="3:M5_m5" Position="200.425 451.245 0" />
        </SegmentedPoints>
        <MiddleWires>
          <MiddleWire PositionInImageFrame="487.718 197.709 0 1" PositionInProbeFrame="25.4865 8.68923 0.586402 1" />
          <MiddleWire PositionInImageFrame="309.881 322.189 0 1" PositionInProbeFrame="34.783 22.6798 0.799139 1" />
          <MiddleWire PositionInImageFrame="427.871 464.893 0 1" PositionInProbeFrame="45.3149 13.3542 0.533175 1" />
        </MiddleWires>
        <ReprojectionError3DList>
          <ReprojectionError3D WireName="8:L1_h1" ErrorMm="0.635348" />
          <ReprojectionError3D WireName="5:H3_l3" ErrorMm="1.24684" />
          <ReprojectionError3D WireName="2:L5_i5" ErrorMm="0.902008" />
        </ReprojectionError3DList>
      </Frame>
    </CalibrationData>
  </ErrorReport>
  <CalibrationFile Timestamp="110713_204145" FileName="110713_204145.Calibration.results.xml" />
</ProbeCalibrationResult>
